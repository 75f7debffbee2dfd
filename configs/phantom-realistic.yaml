# Realistic appearance of the phantom (the same values as pipeline/phantom/presets.py
# APPEARANCE_PRESETS["realistic"]; a test checks that they agree), calibrated with
#   python scripts/phantom_realism.py --phantom <phantom folder>
# against the shared real sinus frames (see benchmarks/phantom_realism.md):
#   endorecon phantom --appearance realistic --out runs/ph-realistic
#   endorecon phantom --config configs/phantom-realistic.yaml --out runs/ph-realistic
phantom:
  texture:
    blotch_strength: 1.0
    blotch_scale_mm: 8.0
    detail_strength: 0.10
    speckle_strength: 0.0
    vessel_strength: 0.2
    vessel_sparsity: 0.6
    bump_strength: 0.45
    bump_scale_mm: 1.1
  endoscope:
    specular: 0.1
    wet_specular: 10.0
    wet_shininess: 120.0
    motion_blur: 0.25
    optical_blur_px: 0.0
    sharpen: 1.8
    noise_sigma: 0.012
    video_crf: 17
