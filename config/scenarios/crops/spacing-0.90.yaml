# Crops: 0.90 m rows, canopy 0.42 m wide (the same share of the row as 0.35 m
# in 0.75 m), 001 path C at 2.5 m/s. The machine's perception expects 0.90 m
# rows over a map 180 cells (3.6 m) wide, the model's three periods plus one of
# delays (narrower does not hold the model, wider puts the navigation point rows
# to the right); the tractor runs 1.80 m track (2 rows).
description: "crops: 0.90 m rows, 1.80 m track, path C, vision rows, 2.5 m/s"
machine: config/machines/jd7700-soybean.yaml
seed: 1
field: {row_spacing_m: 0.90, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0,
        canopy_width_m: 0.42}
drive: {speed_mps: 2.5, distance_m: 100, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: rows}
faults: []
machine_set: [perception.rows.row_spacing_m=0.90, perception.rows.map_cells_lateral=180,
              vehicle.track_width_m=1.80]
