name: qualisys-hybrid
description: >
  Cluster-based set of c3d.org sample 26 Walking_Hybrid_1_*: ASIS, thigh and shank clusters,
  heel, MT1 and MT5. No knee or ankle landmarks, so no knee angle.
markers:
  R_SHO: []
  R_HIP: [R_ASIS]
  R_FEM: [[R_THIGH_1, R_THIGH_2, R_THIGH_3, R_THIGH_4]]
  R_KNE: []
  R_ANK: []
  R_HEE: [R_HEEL]
  R_TOE: [R_MT_5]
  L_SHO: []
  L_HIP: [L_ASIS]
  L_FEM: [[L_THIGH_1, L_THIGH_2, L_THIGH_3, L_THIGH_4]]
  L_KNE: []
  L_ANK: []
  L_HEE: [L_HEEL]
  L_TOE: [L_MT_5]
notes:
  R_HIP: ASIS stands in for the greater trochanter
  L_HIP: ASIS stands in for the greater trochanter
  R_FEM: centroid of the 4-marker thigh cluster stands in for the mid-thigh marker
  L_FEM: centroid of the 4-marker thigh cluster stands in for the mid-thigh marker
  R_KNE: no knee landmark in this set
  L_KNE: no knee landmark in this set
