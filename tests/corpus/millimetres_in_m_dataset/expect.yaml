file: robot.csv
field: length_unit
why: length_unit is m but robot.csv holds millimetres (the cell would be 600 m across).
