file: us_wires.csv
field: 'line 12, column wire'
why: us_wires.csv line 12 names wire 9 of a 9-wire phantom (indices 0 to 8).
