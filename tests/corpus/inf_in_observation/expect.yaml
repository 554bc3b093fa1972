file: us_points.csv
field: 'line 5, column u'
why: us_points.csv line 5 has inf for u.
