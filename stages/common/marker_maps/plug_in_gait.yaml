name: plug-in-gait
description: >
  Vicon Plug-in-Gait lower body (+ upper body where present) and close relatives: c3d.org samples
  03 (gait-pig, gait-pig-nz), 06 (newwalk, Motion Analysis with PiG names), 09 (PlugInC3D),
  10 (TYPE-3: adds RTRC/LTRC trochanter, RLKN lateral knee, RLMA lateral malleolus), 11, 25.
markers:
  R_SHO: [RSHO]
  R_HIP: [RTRC, RASI]
  R_FEM: [RTHI]
  R_KNE: [RLKN, RKNE]
  R_ANK: [RLMA, RANK]
  R_HEE: [RHEE]
  R_TOE: [RTOE]
  L_SHO: [LSHO]
  L_HIP: [LTRC, LASI]
  L_FEM: [LTHI]
  L_KNE: [LLKN, LKNE]
  L_ANK: [LLMA, LANK]
  L_HEE: [LHEE]
  L_TOE: [LTOE]
notes:
  RASI: ASIS stands in for the greater trochanter (about 8-10 cm higher and more anterior); expect a knee-angle offset
  LASI: ASIS stands in for the greater trochanter (about 8-10 cm higher and more anterior); expect a knee-angle offset
  RTOE: PiG TOE is on the 2nd metatarsal head, not the 5th
  LTOE: PiG TOE is on the 2nd metatarsal head, not the 5th
  RTHI: PiG thigh wand marker (lateral, lower third of the thigh)
  LTHI: PiG thigh wand marker (lateral, lower third of the thigh)
