format: factorcal-dataset/1
description: simulated rig 'robotic_us' (factorcal simulate, seed 0)
length_unit: mm
transforms:
- parent: base
  child: flange
  stream: robot.csv
  sigma:
    translation: 0.05
    rotation_deg: 0.01
- parent: tracker
  child: probe_marker
  stream: tracker_probe.csv
  sigma:
    translation: 0.09
    rotation_deg: 0.05
- parent: base
  child: tracker
  unknown: true
- parent: flange
  child: probe_marker
  unknown: true
- parent: tracker
  child: phantom_marker
  stream: tracker_phantom.csv
  sigma:
    translation: 0.09
    rotation_deg: 0.05
- parent: phantom_marker
  child: wires
  value:
    translation:
    - 20.823261072748263
    - -27.914973261114643
    - -120.25706932588805
    quaternion_wxyz:
    - 0.9998995303936641
    - -0.01143639296657633
    - -0.006721585714811936
    - -0.004995830253573538
- parent: probe_marker
  child: image
  unknown: true
sensors:
  us:
    kind: ultrasound
    frame: image
    pixel_spacing: unknown
    image_size:
    - 640
    - 480
targets:
  zph:
    kind: wires
    frame: wires
    wires:
    - - - -10.0
        - 0.0
        - 20.0
      - - -10.0
        - 100.0
        - 20.0
    - - - -10.0
        - 0.0
        - 20.0
      - - 10.0
        - 100.0
        - 20.0
    - - - 10.0
        - 0.0
        - 20.0
      - - 10.0
        - 100.0
        - 20.0
    - - - -10.0
        - 0.0
        - 30.0
      - - -10.0
        - 100.0
        - 30.0
    - - - 10.0
        - 0.0
        - 30.0
      - - -10.0
        - 100.0
        - 30.0
    - - - 10.0
        - 0.0
        - 30.0
      - - 10.0
        - 100.0
        - 30.0
    - - - -10.0
        - 0.0
        - 40.0
      - - -10.0
        - 100.0
        - 40.0
    - - - -10.0
        - 0.0
        - 40.0
      - - 10.0
        - 100.0
        - 40.0
    - - - 10.0
        - 0.0
        - 40.0
      - - 10.0
        - 100.0
        - 40.0
observations:
- sensor: us
  target: zph
  sigma_px: 0.5
  file: us_wires.csv
