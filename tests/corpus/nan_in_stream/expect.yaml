file: robot.csv
field: 'line 7, column y'
why: robot.csv line 7 has nan for y.
