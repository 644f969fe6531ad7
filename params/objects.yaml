# Object database for the marker annotator (dissertation §2.3, Table 2.1, Fig 2.4).
# A data file, not node parameters. Units: metres, degrees.
# Each object stands on a pedestal with a ring of ArUco markers; marker ids default to
# consecutive blocks (first_marker_id, or following the previous object).
# shape: 1-3 primitives stacked bottom-up: box {size: [x, y]}, pyramid {size, top_size},
# cylinder {radius}, cone {radius, top_radius}; each with a height.
# offset: the object frame in the pedestal frame ({xyz, yaw_deg}); identity when omitted.
dictionary: DICT_4X4_1000
pedestal:          # dissertation: 12 markers of 31 mm on a thin circular pedestal
  radius: 0.113
  thickness: 0.003
  ring_radius: 0.090
  marker_size: 0.031
  n_markers: 12
objects:
  - label: PB-A
    name: Plastic Bottle A
    feature: tall object
    rgba: [0.55, 0.75, 0.95, 1.0]
    shape:
      - {type: cylinder, radius: 0.034, height: 0.150}
      - {type: cone, radius: 0.034, top_radius: 0.014, height: 0.045}
      - {type: cylinder, radius: 0.014, height: 0.020}
  - label: PB-B
    name: Plastic Bottle B
    feature: tall object
    rgba: [0.30, 0.80, 0.45, 1.0]
    shape:
      - {type: box, size: [0.062, 0.062], height: 0.140}
      - {type: pyramid, size: [0.062, 0.062], top_size: [0.024, 0.024], height: 0.040}
      - {type: cylinder, radius: 0.013, height: 0.022}
  - label: P-A
    name: Pouch A
    feature: deformable object
    rgba: [0.95, 0.55, 0.20, 1.0]
    shape:
      - {type: box, size: [0.110, 0.034], height: 0.095}
      - {type: pyramid, size: [0.110, 0.034], top_size: [0.104, 0.004], height: 0.030}
  - label: P-B
    name: Pouch B
    feature: deformable object
    rgba: [0.85, 0.25, 0.60, 1.0]
    offset: {xyz: [0.0, 0.0, 0.0], yaw_deg: 15.0}
    shape:
      - {type: box, size: [0.090, 0.040], height: 0.080}
      - {type: pyramid, size: [0.090, 0.040], top_size: [0.070, 0.006], height: 0.028}
  - label: C-A
    name: Can A
    feature: small object
    rgba: [0.85, 0.15, 0.15, 1.0]
    shape:
      - {type: cylinder, radius: 0.033, height: 0.085}
      - {type: cone, radius: 0.033, top_radius: 0.028, height: 0.008}
  - label: C-B
    name: Can B
    feature: small object
    rgba: [0.95, 0.85, 0.20, 1.0]
    shape:
      - {type: cylinder, radius: 0.026, height: 0.052}
      - {type: cylinder, radius: 0.023, height: 0.005}
