file: dataset.yaml
field: 'observations[0]'
why: The ultrasound sensor is paired with a checkerboard target.
