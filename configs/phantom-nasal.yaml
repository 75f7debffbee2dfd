# Procedural nasal cavity (septum, inferior/middle/superior turbinates, meatus >= 3 mm,
# nasopharynx; closed), flown from the vestibule along the middle meatus into the nasopharynx:
#   endorecon phantom --config configs/phantom-nasal.yaml --appearance realistic --out runs/ph-nasal
phantom:
  anatomy: nasal
  path:
    start_mm: 4.0
    length_mm: 40.0
    lateral_offset: 0.12
    look_ahead_mm: 10.0
    view_wander_deg: 4.0
    roll_deg: 10.0
    min_clearance_mm: 1.5
