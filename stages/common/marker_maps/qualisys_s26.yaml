name: qualisys-s26
description: >
  Qualisys-style full lower-limb set of c3d.org sample 26 (Capture0002-0004, 240 Hz):
  r_knjntln = knee joint line, r_suppat = suprapatellar, r_tubtib = tibial tuberosity.
markers:
  R_SHO: [r_shoulder]
  R_HIP: [r_asis]
  R_FEM: []
  R_KNE: [r_knjntln]
  R_ANK: [r_ankle]
  R_HEE: [r_heel]
  R_TOE: [r_toe]
  L_SHO: [l_shoulder]
  L_HIP: [l_asis]
  L_FEM: []
  L_KNE: [l_knjntln]
  L_ANK: [l_ankle]
  L_HEE: [l_heel]
  L_TOE: [l_toe]
notes:
  R_HIP: ASIS stands in for the greater trochanter
  L_HIP: ASIS stands in for the greater trochanter
  R_FEM: no lateral thigh marker in this set (suprapatellar marker is anterior at the knee)
  L_FEM: no lateral thigh marker in this set (suprapatellar marker is anterior at the knee)
  R_KNE: knee joint-line marker stands in for the lateral epicondyle
  L_KNE: knee joint-line marker stands in for the lateral epicondyle
