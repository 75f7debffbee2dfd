# Partial-CT nasal case: the real CT-derived nasal patches (vestibule, respiratory and olfactory
# regions; centimetres; open, with gaps where a patch is missing). They are not a tube: the camera
# path is the max-clearance route through their enclosed air from the vestibule.
#   endorecon phantom --config configs/phantom-nasal-patches.yaml --out runs/ph-nasal-patches \
#     --mesh ../shared/data/upper-airway-pd01/vest.stl.gz --mesh ../shared/data/upper-airway-pd01/resp2.stl.gz \
#     --mesh ../shared/data/upper-airway-pd01/olf.stl.gz --units cm --appearance realistic
phantom:
  path:
    air_path: true
    min_clearance_mm: 1.5
    start_mm: 0.5
    length_mm: 12.0
    lateral_offset: 0.1
    look_ahead_mm: 8.0
    view_wander_deg: 3.0
    roll_deg: 8.0
