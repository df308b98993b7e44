# Crops: 0.38 m (15 in) rows, canopy 0.18 m wide (the same share of the row as
# 0.35 m in 0.75 m), 001 path C at 2.5 m/s. The machine's perception expects
# 0.38 m rows over a map 76 cells (1.52 m) wide, the model's three periods plus
# one of delays (wider puts the navigation point rows to the right), and the
# tractor runs 1.52 m track (4 rows) on 0.23 m row-crop tyres so that both tyres
# run centred in an inter-row, 6.5 cm from the stems each side.
description: "crops: 0.38 m rows, 1.52 m track, path C, vision rows, 2.5 m/s"
machine: config/machines/jd7700-soybean.yaml
seed: 1
field: {row_spacing_m: 0.38, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0,
        canopy_width_m: 0.18}
drive: {speed_mps: 2.5, distance_m: 100, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: rows}
faults: []
machine_set: [perception.rows.row_spacing_m=0.38, perception.rows.map_cells_lateral=76,
              vehicle.track_width_m=1.52, vehicle.tyre_width_m=0.23]
