file: robot.csv
field: column qz
why: robot.csv has no qz column.
