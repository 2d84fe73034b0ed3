# Does refilling the samples the identifier doubts help? fill.with.min_confidence treats labelled
# samples with a lower confidence as gaps (filled by the same cubic Bezier, flagged as filled).
#
#   kinegait simulate cohort kinegait-sim            # 5 subjects x 8 trials with truth/
#   kinegait ablate pipelines/ablations/fill-min-confidence.yaml --scheduler local --workers 2
kinegait: 1
ablation: fill-min-confidence
description: >
  Labelled samples below a confidence threshold refilled by the paper's cubic Bezier, against
  keeping every labelled sample (the paper's pipeline, min_confidence 0).
base: ../paper.yaml
trials: ../../kinegait-sim/manifest.csv
design: grid
factors:
  fill.with.min_confidence: [0.0, 0.4, 0.5, 0.6]
metrics: gait
