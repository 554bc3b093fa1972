file: robot.csv
field: line 2
why: robot.csv has a header and no rows.
