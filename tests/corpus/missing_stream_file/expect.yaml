file: dataset.yaml
field: 'transforms[0].stream'
why: dataset.yaml names robot.csv as a stream but the file is not in the directory.
also: [robot.csv]
