# A preset of fcos_tiny, shipped with the plugin: `loop train detector=fcos_small`.
defaults:
  - fcos_tiny
  - _self_

channels: 16
