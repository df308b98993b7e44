# Crops: 0.50 m (20 in) rows, canopy 0.23 m wide (the same share of the row as
# 0.35 m in 0.75 m), 001 path C at 2.5 m/s. The machine's perception expects
# 0.50 m rows over a map 100 cells (2.0 m) wide, the model's three periods plus
# one of delays (wider puts the navigation point rows to the right), and the
# tractor runs 2.00 m track (4 rows) on 0.32 m tyres so that both tyres run
# centred in an inter-row, 8 cm from the stems each side.
description: "crops: 0.50 m rows, 2.00 m track, path C, vision rows, 2.5 m/s"
machine: config/machines/jd7700-soybean.yaml
seed: 1
field: {row_spacing_m: 0.50, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0,
        canopy_width_m: 0.23}
drive: {speed_mps: 2.5, distance_m: 100, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: rows}
faults: []
machine_set: [perception.rows.row_spacing_m=0.50, perception.rows.map_cells_lateral=100,
              vehicle.track_width_m=2.00,
              vehicle.tyre_width_m=0.32]
