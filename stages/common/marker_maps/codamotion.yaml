name: codamotion
description: >
  Codamotion active-marker gait set with wands (c3d.org sample 00, codamotion_gaitwands_1997).
markers:
  R_SHO: []
  R_HIP: [R.Hip, R.ASIS]
  R_FEM: [[R.Ant.Fem., R.Post.Fem.], R.Ant.Fem.]
  R_KNE: [R.Knee]
  R_ANK: [R.Ankle]
  R_HEE: [R.Heel]
  R_TOE: [R.Toe]
  L_SHO: []
  L_HIP: [L.Hip, L.ASIS]
  L_FEM: [[L.Ant.Fem., L.Post.Fem.], L.Ant.Fem.]
  L_KNE: [L.Knee]
  L_ANK: [L.Ankle]
  L_HEE: [L.Heel]
  L_TOE: [L.Toe]
notes:
  R.Hip: Codamotion lateral hip marker (near the greater trochanter, not a joint centre)
  L.Hip: Codamotion lateral hip marker (near the greater trochanter, not a joint centre)
  R_SHO: no shoulder marker in this set
  L_SHO: no shoulder marker in this set
  R_FEM: midpoint of the anterior/posterior femoral wand markers stands in for the mid-thigh marker
  L_FEM: midpoint of the anterior/posterior femoral wand markers stands in for the mid-thigh marker
