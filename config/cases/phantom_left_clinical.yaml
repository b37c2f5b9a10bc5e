# Second sample case: the built-in phantom_left anatomy and defect with a lattice of clinical pore
# size (issue 9). Channels 2r = 0.50 mm, inside the 300-600 µm range of bone ingrowth and the
# 100-500 µm pore range the metrics recommend; struts t - 2r = 0.50 mm, the smallest strut we assume
# selective laser sintering builds reliably (polyamide / PA12 SLS, ~0.4 mm laser spot: about 0.5 mm
# minimum wall). With round channels a 0.5 mm pore and a 0.5 mm strut give an exact porosity of
# (3 pi r^2 t - 8 sqrt(2) r^3) / t^3 = 41 %, below the 50-90 % band: more porosity at this pore size
# means thinner struts than SLS can print, so metrics.json flags the porosity, not the struts.
case:
  id: phantom_left_clinical
  description: Synthetic head CT, 40 mm left body defect; clinical lattice (0.5 mm channels, 0.5 mm struts).
input:
  kind: phantom
  phantom:
    seed: 1
    defect:
      side: left
      length_mm: 40
# The resection planes of phantom_left (they match the phantom's ground truth).
defect:
  side: left
  planes:
    - point: [14.283879, -42.088725, -26.0]
      normal: [0.854484, 0.519478, 0.0]
    - point: [34.950275, -8.782902, -22.583333]
      normal: [-0.299048, -0.954238, 0.0]
repair:
  method: auto
lattice:
  radius_mm: 0.25
  spacing_mm: 1.0
  segments: 16
fabrication:
  beam_diameter_mm: 0.4
