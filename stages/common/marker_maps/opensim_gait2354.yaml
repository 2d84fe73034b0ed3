name: opensim-gait2354
description: >
  OpenSim Gait2354 example marker set (realgait/opensim/gait2354_subject01_walk1, TRC in mm).
  Treadmill-like trial; thigh and shank clusters, no lateral knee or ankle markers.
markers:
  R_SHO: [R.Acromium]
  R_HIP: [R.ASIS]
  R_FEM: [[R.Thigh.Upper, R.Thigh.Front, R.Thigh.Rear], R.Thigh.Front]
  R_KNE: []
  R_ANK: []
  R_HEE: [R.Heel]
  R_TOE: [R.Toe.Lat, R.Toe.Tip]
  L_SHO: [L.Acromium]
  L_HIP: [L.ASIS]
  L_FEM: [[L.Thigh.Upper, L.Thigh.Front, L.Thigh.Rear], L.Thigh.Front]
  L_KNE: []
  L_ANK: []
  L_HEE: [L.Heel]
  L_TOE: [L.Toe.Lat, L.Toe.Tip]
notes:
  R_HIP: ASIS stands in for the greater trochanter
  L_HIP: ASIS stands in for the greater trochanter
  R_KNE: no lateral epicondyle marker in this set (knee angle cannot be computed from markers)
  L_KNE: no lateral epicondyle marker in this set (knee angle cannot be computed from markers)
  R_ANK: no lateral malleolus marker in this set
  L_ANK: no lateral malleolus marker in this set
  R.Toe.Lat: lateral toe marker stands in for the 5th metatarsal head
  L.Toe.Lat: lateral toe marker stands in for the 5th metatarsal head
