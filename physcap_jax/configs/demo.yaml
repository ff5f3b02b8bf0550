# Bundled demo scene of `physcap demo` (package data; configs/ holds other examples).
#
# The 18-part body stands on the ground with hold motors (they keep the initial joint
# angles), is pushed from its right side at the thorax, then its motors switch off
# (controller.passive_after) and it falls passively to its left onto a flight of stairs
# (static boxes) beside it. The body faces +x with its left along +y.
body: vondrak18
height: 1.75
mass: 75.0
# dt defaults to 1/120 s (SPEC); a rounded value such as 0.0083333 adds a step
duration: 3.0
seed: 0
environment:
  ground: {normal: [0, 0, 1], offset: 0.0, friction: 1.0, restitution: 0.0}
  boxes:                   # three steps rising along +y, 0.15 m each
    - {center: [0.0, 0.55, 0.075], size: [1.6, 0.3, 0.15]}
    - {center: [0.0, 0.85, 0.15], size: [1.6, 0.3, 0.3]}
    - {center: [0.0, 1.15, 0.225], size: [1.6, 0.3, 0.45]}
initial:
  pose: stand
  velocity: zero
controller:
  type: hold
  alpha: 0.1
  softness: 0.0001
  gamma: 120.0
  passive_after: 0.8         # s; motors off from here on: a passive fall
pushes:
  - {body: thorax, force: [0, 250, 0], start: 0.3, duration: 0.3}
