format: factorcal-dataset/1
length_unit: mm
transforms:
- {parent: tracker, child: probe_marker, stream: tracker_probe.csv, sigma: {translation: 0.09, rotation_deg: 0.05}}
- {parent: tracker, child: phantom_marker, stream: tracker_phantom.csv, sigma: {translation: 0.09, rotation_deg: 0.05}}
- parent: phantom_marker
  child: wires
  value: {translation: [20.823261, -27.914973, -120.257069], quaternion_wxyz: [0.99989953, -0.01143639, -0.00672159, -0.00499583]}
- {parent: probe_marker, child: image, unknown: true}
sensors:
  us: {kind: ultrasound, frame: image, pixel_spacing: unknown}
targets:
  zph:
    kind: wires
    frame: wires
    wires:
    - [[-10, 0, 20], [-10, 100, 20]]
    - [[-10, 0, 20], [10, 100, 20]]
    - [[10, 0, 20], [10, 100, 20]]
    - [[-10, 0, 30], [-10, 100, 30]]
    - [[10, 0, 30], [-10, 100, 30]]
    - [[10, 0, 30], [10, 100, 30]]
    - [[-10, 0, 40], [-10, 100, 40]]
    - [[-10, 0, 40], [10, 100, 40]]
    - [[10, 0, 40], [10, 100, 40]]
observations:
- {sensor: us, target: zph, file: us_wires.csv, sigma_px: 0.5}
