file: robot.csv
field: 'line 10, column t'
why: robot.csv has two different poses at t = 7 s (lines 9 and 10).
