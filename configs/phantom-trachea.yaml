# Phantom from the real CT-derived upper airway (pharynx + larynx + trachea, centimetres):
#   endorecon phantom --config configs/phantom-trachea.yaml --out runs/phantom-real \
#     --mesh ../shared/data/upper-airway-pd01/pharynx.stl.gz \
#     --mesh ../shared/data/upper-airway-pd01/larynx.stl.gz \
#     --mesh ../shared/data/upper-airway-pd01/trachea.stl.gz --units cm
# The centreline starts at the pharynx (the first file); the glottis is ~85 mm along it and the
# trachea runs from ~110 mm to ~195 mm. This preset flies 30 mm down the trachea.
phantom:
  path:
    start_mm: 120.0
    length_mm: 30.0
