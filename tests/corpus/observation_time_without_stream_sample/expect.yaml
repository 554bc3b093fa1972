file: us_points.csv
field: 'line 9, column t'
why: us_points.csv line 9 is at t = 7.5 s, where robot.csv has no sample.
also: [robot.csv]
