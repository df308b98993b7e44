# The combine of seed 000 following the cut/uncut edge of standing corn at
# 3.5 km/h (000 drove 2.5-4 km/h): eight 0.76 m rows under the header, the
# edge halfway between the last cut row and the first standing one.
description: JD 9660 STS on the cut edge of corn, vision edge, 1.0 m/s
machine: config/machines/jd9660sts-corn.yaml
seed: 5
field: {row_spacing_m: 0.76, plant_height_m: 2.4, plant_height_sd_m: 0.15,
        canopy_width_m: 0.55, plant_spacing_m: 0.2, rows_each_side: 8, crop: corn,
        edge_offset_m: 3.04, uncut_side: right,
        path: {kind: straight}, weeds_per_m2: 0, gap_fraction: 0}
drive: {speed_mps: 1.0, distance_m: 100, start_offset_m: 0.1, start_heading_deg: 0}
guidance: {mode: edge}
faults: []
