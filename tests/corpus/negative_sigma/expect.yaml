file: dataset.yaml
field: 'observations[0].sigma_px'
why: The observation's sigma_px is negative.
