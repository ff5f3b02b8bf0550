# Free rigid objects only (no character): two boxes and a sphere dropped onto a flight of
# stairs, the middle tread slippery. Run: physcap simulate configs/objects_on_stairs.yaml
body: none
duration: 2.0
seed: 0
environment:
  ground: {normal: [0, 0, 1], offset: 0.0, friction: 0.8, restitution: 0.0}
  boxes:                   # three treads rising along +y, 0.15 m each
    - {center: [0.0, 0.3, 0.075], size: [1.2, 0.3, 0.15]}
    - {center: [0.0, 0.6, 0.15], size: [1.2, 0.3, 0.3], friction: 0.1}
    - {center: [0.0, 0.9, 0.225], size: [1.2, 0.3, 0.45]}
objects:
  - {shape: box, size: [0.2, 0.2, 0.2], mass: 2.0, pos: [-0.3, 0.9, 0.8], quat: [1, 0, 0, 0],
     vel: [0, -0.5, 0], angvel: [0, 0, 0]}
  - {shape: box, size: [0.3, 0.15, 0.1], mass: 1.0, pos: [0.3, 0.6, 0.6], quat: [1, 0, 0, 0],
     vel: [0, 0, 0], angvel: [2.0, 0, 0]}
  - {shape: sphere, size: [0.1], mass: 0.5, pos: [0.0, 1.0, 1.0], quat: [1, 0, 0, 0],
     vel: [0, -1.0, 0], angvel: [0, 0, 0]}
