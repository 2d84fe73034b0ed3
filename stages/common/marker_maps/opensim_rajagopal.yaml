name: opensim-rajagopal
description: >
  OpenSim Rajagopal model example walk (realgait/opensim/rajagopal_motion_capture_walk, TRC in mm).
markers:
  R_SHO: [R.Shoulder]
  R_HIP: [R.ASIS]
  R_FEM: [[R.TH1, R.TH2, R.TH3], R.TH1]
  R_KNE: [R.Knee]
  R_ANK: [R.Ankle]
  R_HEE: [R.Heel]
  R_TOE: [R.MT5, R.Toe]
  L_SHO: [L.Shoulder]
  L_HIP: [L.ASIS]
  L_FEM: [[L.TH1, L.TH2, L.TH3], L.TH1]
  L_KNE: [L.Knee]
  L_ANK: [L.Ankle]
  L_HEE: [L.Heel]
  L_TOE: [L.MT5, L.Toe]
notes:
  R_HIP: ASIS stands in for the greater trochanter
  L_HIP: ASIS stands in for the greater trochanter
  R_FEM: centroid of the thigh cluster TH1-3 stands in for the mid-thigh marker
  L_FEM: centroid of the thigh cluster TH1-3 stands in for the mid-thigh marker
