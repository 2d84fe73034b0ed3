name: opencap
description: >
  OpenCap validation mocap marker set after AddBiomechanics (realgait/opencap, Subject4 and
  OpenCapUnfiltered). Virtual hip joint centres R_HJC/L_HJC are stored in the files.
markers:
  R_SHO: [R_Shoulder]
  R_HIP: [R_HJC, R_HJC_reg, r.ASIS]
  R_FEM: [[r_thigh1, r_thigh2, r_thigh3, r_thigh4], r_thigh1]
  R_KNE: [r_knee]
  R_ANK: [r_ankle]
  R_HEE: [r_calc]
  R_TOE: [r_5meta, r_toe]
  L_SHO: [L_Shoulder]
  L_HIP: [L_HJC, L_HJC_reg, L.ASIS]
  L_FEM: [[L_thigh1, L_thigh2, L_thigh3, L_thigh4], L_thigh1]
  L_KNE: [L_knee]
  L_ANK: [L_ankle]
  L_HEE: [L_calc]
  L_TOE: [L_5meta, L_toe]
notes:
  R_HJC: virtual hip joint centre (deeper and ~2 cm lower than the greater trochanter); has gaps in some trials
  L_HJC: virtual hip joint centre (deeper and ~2 cm lower than the greater trochanter); has gaps (83 % in subject4_walkingTS3)
  r.ASIS: ASIS stands in for the greater trochanter
  L.ASIS: ASIS stands in for the greater trochanter
  R_FEM: centroid of the lateral thigh cluster stands in for the mid-thigh marker
  L_FEM: centroid of the lateral thigh cluster stands in for the mid-thigh marker
