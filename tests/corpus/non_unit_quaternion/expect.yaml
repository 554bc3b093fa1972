file: robot.csv
field: 'line 9, columns qw,qx,qy,qz'
why: robot.csv line 9 has a quaternion of norm 0.51 (qx mistyped as 0.5).
