# Objects closer together: harder for the poke safety check and the clustering.
scene:
  placement:
    region_min: [0.38, -0.22]
    region_max: [0.7, 0.22]
    min_gap_m: 0.03
