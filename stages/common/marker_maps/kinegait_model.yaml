name: kinegait-model
description: >
  Files whose markers already carry the 14 kinegait model names (kinegait's own C3D/TRC
  exports from the report folder, generated trajectories of `kinegait demo`).
markers:
  R_SHO: [R_SHO]
  R_HIP: [R_HIP]
  R_FEM: [R_FEM]
  R_KNE: [R_KNE]
  R_ANK: [R_ANK]
  R_HEE: [R_HEE]
  R_TOE: [R_TOE]
  L_SHO: [L_SHO]
  L_HIP: [L_HIP]
  L_FEM: [L_FEM]
  L_KNE: [L_KNE]
  L_ANK: [L_ANK]
  L_HEE: [L_HEE]
  L_TOE: [L_TOE]
notes: {}
