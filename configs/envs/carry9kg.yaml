# A 9 kg weight carried in the right hand (a 0.1 x 0.1 x 0.2 m box hanging below it):
# a lighter configs/envs/carry13kg.yaml, to find the load a walk survives.
# physcap replay configs/controllers/walk.json --env configs/envs/carry9kg.yaml --out DIR
attachments:
  - {body: r_hand, shape: box, size: [0.1, 0.1, 0.2], mass: 9.0, offset: [0, 0, -0.1]}
