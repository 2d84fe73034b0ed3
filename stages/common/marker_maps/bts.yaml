name: bts
description: >
  BTS gait set of the Kinetics Toolkit sample (realgait/ktk/c3d_sample_BTS, Y-up): wands
  ("bar 1" thigh, "bar 2" shank), "knee 1" lateral knee, heel and metatarsal markers; no ankle.
markers:
  R_SHO: [r should]
  R_HIP: [r asis]
  R_FEM: [r bar 1]
  R_KNE: [r knee 1]
  R_ANK: []
  R_HEE: [r heel]
  R_TOE: [r met]
  L_SHO: [l should]
  L_HIP: [l asis]
  L_FEM: [l bar 1]
  L_KNE: [l knee 1]
  L_ANK: []
  L_HEE: [l heel]
  L_TOE: [l met]
notes:
  R_HIP: ASIS stands in for the greater trochanter
  L_HIP: ASIS stands in for the greater trochanter
  R_FEM: thigh wand marker (offset laterally from the thigh)
  L_FEM: thigh wand marker (offset laterally from the thigh)
  R_ANK: no ankle marker in this set
  L_ANK: no ankle marker in this set
  R_TOE: metatarsal marker (5th metatarsal head in the BTS protocol, unverified)
  L_TOE: metatarsal marker (5th metatarsal head in the BTS protocol, unverified)
