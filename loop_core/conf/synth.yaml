# `loop synth`: generate a LOOP-like tabletop dataset (docs/synth.md).
#   loop synth                                   # the demo dataset into data/demo
#   loop synth dataset=paper out=data/paper
#   loop synth variant=stitched                  # LOOP^S of the demo dataset (paper 4.A)
#   loop synth variant=random source=data/mine backgrounds=[wood,clutter] n=300 out=data/mine_aug
defaults:
  - config
  - _self_

variant: video            # video: the generator | stitched: LOOP^S (template crops at the ground-truth
                          # poses of `source`) | random: crops of `source`'s first frames at random poses
out: null                 # output folder (default: dataset.root; variant stitched: <source>_stitched)
overwrite: false          # regenerate scenes made with another recipe (complete ones are skipped otherwise)
workers: 0                # processes (0: one per CPU; 1: in this process)
contact_sheets: true      # <out>/contact_sheets/<scene>.png: frames with the ground truth drawn
source: null              # stitched / random: the dataset to take crops from (default: dataset.root,
                          # generated first if missing)
backgrounds: null         # stitched / random: background families or image files (default: stitched:
                          # each scene's own family; random: all four families)
template_frame: 0         # stitched / random: the frame crops are cut from (first fully visible after it)
n: 200                    # random: images to make
angle_step: ${codec.angle_step}   # random: every bin of this many degrees gets a crop of every part
