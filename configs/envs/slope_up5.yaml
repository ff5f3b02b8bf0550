# A 5-degree slope rising along +x (the walk's direction): walk uphill.
# physcap replay configs/controllers/walk.json --env configs/envs/slope_up5.yaml --out DIR
environment:
  # normal of the plane z = x tan(5 deg) through the origin: (-sin 5, 0, cos 5)
  ground: {normal: [-0.0871557, 0.0, 0.9961947], offset: 0.0, friction: 1.0, restitution: 0.0}
