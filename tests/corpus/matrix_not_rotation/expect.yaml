file: dataset.yaml
field: 'transforms[1].value.matrix'
why: A known flange->probe_mount matrix has a rotation part that is not orthonormal.
