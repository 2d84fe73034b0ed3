kinegait: 1
name: mocap
description: >
  Marker trajectories from motion capture (C3D / TRC / realgait npz), no images:
  cubic Bezier gap filling, the paper's gradient event detection and spatio-temporal analysis,
  and the local report folder.
stages:
  source:
    use: mocap
  fill:
    use: bezier
    with: {max_gap_s: 0.3}
  events:
    use: events-gradient
    inputs: {markers: fill.markers}
  analyze:
    use: spatiotemporal
    inputs: {markers: fill.markers, events: events.events}
  report:
    use: report-folder
    inputs: {gait: analyze.gait, markers: fill.markers}
