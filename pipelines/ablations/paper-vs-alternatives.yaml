# The method's algorithm against the alternatives, one factor at a time around the paper's
# pipeline: marker detection, depth restoration, identification, gap filling and gait events,
# measured against the simulator's ground truth (events, steps, strides, knee angle).
#
#   kinegait simulate cohort kinegait-sim            # 5 subjects x 8 trials with truth/
#   kinegait ablate pipelines/ablations/paper-vs-alternatives.yaml --plan
#   kinegait ablate pipelines/ablations/paper-vs-alternatives.yaml --scheduler local --workers 2
#
# Trial arguments after the spec replace `trials:` (e.g. another cohort's manifest.csv).
kinegait: 1
ablation: paper-vs-alternatives
description: >
  The paper's kernel-cluster detector, histogram depth restoration, subject-model identifier,
  cubic Bezier filling and global-gradient events, each swapped for its alternatives with
  everything else kept (one-at-a-time design).
base: ../paper.yaml
trials: ../../kinegait-sim/manifest.csv
design: one-at-a-time
factors:
  detect: [kernel-cluster, fixed-threshold, simple-blob]
  identify.with.depth_method: [sphere-centre, histogram, ring-median]
  identify.with.lateral_median_s: [0.15, 0]   # step 2e (subject-model 1.36) on / off
  identify: [subject-model, tracking]
  fill: [bezier, linear, cubic-spline, rigid-segment]
  events: [events-gradient, events-zeni, events-desailly, events-oconnor]
metrics: gait
