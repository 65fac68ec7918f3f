# The default evaluation of deploy/run_all.sh: a few minutes on a laptop CPU.
# First the paper's case study: a broken-down car (hazard lights, a warning
# triangle behind it) stands in the ego lane of a two-way rural road while
# cars come the other way; the end-to-end planner stops behind it, and the
# slow system decides when and how to pass. Then two short urban routes with
# Leaderboard 1.0 scenarios the fast system handles on its own.
version: 1
description: deploy/run_all.sh default - the paper's case study and two urban routes
routes:
  - id: case-study-broken-down-car
    town: town01
    path: [w, s]
    start_frac: 0.05
    end_frac: 0.8
    traffic: {vehicles: 10, pedestrians: 0}
    scenarios:
      - id: broken-down-car
        type: broken_down_vehicle
        trigger_m: 120
        # three oncoming cars 28 m apart at 20 km/h: the pass must wait for a gap
        params: {oncoming: 3, oncoming_gap_m: 28.0, oncoming_speed_mps: 5.56}
  - id: town02-red-light-runner
    town: town02
    path: [b1, b2, b3]
    start_frac: 0.3
    end_frac: 0.7
    traffic: {vehicles: 20, pedestrians: 6}
    scenarios:
      - {type: red_light_runner, trigger_m: 50}
  - id: town02-grid
    town: town02
    path: [a1, b1, b2, c2]
    start_frac: 0.2
    end_frac: 0.6
    traffic: {vehicles: 25, pedestrians: 8}
