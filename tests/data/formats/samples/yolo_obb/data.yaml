# a hand-written Ultralytics-style data.yaml (as in Ultralytics' OBB docs)
train: images/train
val: images/train
names:
  0: plane
  1: storage tank
