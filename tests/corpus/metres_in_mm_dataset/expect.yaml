file: robot.csv
field: length_unit
why: length_unit is mm but robot.csv holds metres (the cell would be 0.6 mm across).
