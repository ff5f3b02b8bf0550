# A slippery floor: Coulomb friction 0.3 (the default ground has 1.0).
# physcap replay configs/controllers/walk.json --env configs/envs/friction03.yaml --out DIR
environment:
  ground: {normal: [0, 0, 1], offset: 0.0, friction: 0.3, restitution: 0.0}
