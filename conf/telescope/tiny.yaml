# A small pupil for fast tests and demos: same ELT geometry at 48 pixels across.
defaults:
  - elt
  - _self_
name: tiny
pupil_pixels: 48
supersampling: 2
