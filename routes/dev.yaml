# Short routes for quick iteration (a few minutes of sim time in all).
version: 1
description: Quick development routes
routes:
  - id: dev-town02-grid
    town: town02
    path: [a1, b1, b2, c2]
    start_frac: 0.2
    end_frac: 0.6
    traffic: {vehicles: 25, pedestrians: 8}
  - id: dev-town01-broken-down
    town: town01
    path: [w, s]
    start_frac: 0.05
    end_frac: 0.8
    traffic: {vehicles: 10, pedestrians: 0}
    scenarios:
      - {type: broken_down_vehicle, trigger_m: 120}
  - id: dev-town02-red-light
    town: town02
    path: [b1, b2, b3]
    start_frac: 0.3
    end_frac: 0.7
    traffic: {vehicles: 20, pedestrians: 6}
    scenarios:
      - {type: red_light_runner, trigger_m: 50}
