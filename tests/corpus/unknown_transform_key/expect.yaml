file: dataset.yaml
field: 'transforms[0].sigmas'
why: The robot stream's noise is given under 'sigmas' instead of 'sigma'.
