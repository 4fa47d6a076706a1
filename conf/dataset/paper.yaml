# The paper-sized synthetic dataset: 15 scenes, 477 frames each at 640x480.
name: paper
root: data/paper
