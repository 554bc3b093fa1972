file: dataset.yaml
field: 'observations[0]'
why: The cross sits in frame phantom, which no transform joins to the robot base (base->phantom is missing).
