kinegait: 1
name: paper
description: >
  The method end to end: Kinect v2 IR + depth frames -> walkway region of interest ->
  marker candidates (kernel clustering) -> labelled 3-D markers (subject model) -> cubic Bezier
  gap filling -> the paper's global-gradient gait events -> spatio-temporal parameters and
  knee angle -> the local report folder. Swap `events` for events-zeni / events-desailly /
  events-oconnor, or `fill` for linear / cubic-spline / rigid-segment, for ablation studies.
stages:
  source:
    use: recording            # auto-detects trial stores, frame folders, ROS bags, Azure MKV
  clean:
    use: walkway-roi
  detect:
    use: kernel-cluster
  identify:
    use: subject-model
  fill:
    use: bezier
    with: {max_gap_s: 0.3}
    inputs: {markers: identify.markers}
  events:
    use: events-gradient
    inputs: {markers: fill.markers}
  analyze:
    use: spatiotemporal
    inputs: {markers: fill.markers, events: events.events}
  report:
    use: report-folder
    inputs: {gait: analyze.gait, markers: fill.markers, scene: clean.scene}
