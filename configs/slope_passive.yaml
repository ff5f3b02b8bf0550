# The 13-part body starts standing on a 10-degree slope rising along +x with its motors
# holding the stand pose, is pushed backwards at the torso, and its motors switch off:
# it falls passively down the slope. Run: physcap simulate configs/slope_passive.yaml
body: vondrak13
height: 1.70
mass: 70.0
duration: 2.5
seed: 0
environment:
  # normal of a plane tilted by 10 degrees about y: (-sin 10, 0, cos 10)
  ground: {normal: [-0.173648, 0.0, 0.984808], offset: 0.0, friction: 0.6, restitution: 0.0}
initial:
  pose: stand
  velocity: zero
controller:
  type: hold
  alpha: 0.1
  softness: 0.0001
  gamma: 120.0
  passive_after: 0.5
pushes:
  - {body: torso, force: [-150, 0, 0], start: 0.2, duration: 0.3}
