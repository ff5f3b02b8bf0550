# A 10 cm step down: the character starts on a static platform (top z = 0) that ends at
# x = 1.5 m; beyond it the ground is 10 cm lower (z = -0.1).
# physcap replay configs/controllers/walk.json --env configs/envs/step_down10.yaml --out DIR
environment:
  ground: {normal: [0, 0, 1], offset: -0.1, friction: 1.0, restitution: 0.0}
  boxes:
    # x from -20 to 1.5 m, y from -2 to 2 m, z from -0.1 to 0
    - {center: [-9.25, 0.0, -0.05], size: [21.5, 4.0, 0.1], friction: 1.0}
