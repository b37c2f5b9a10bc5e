# Benchmark case of issue #30 (not in CI): phantom_left_gyroid at a clinical pore size, a sheet gyroid
# of 1.0 mm period at 60 % porosity (pores about 0.4 mm). Measured: the scaffold stage's benchmark TSV
# (logs/phantom_left_gyroid_1mm/scaffold.benchmark.tsv); figures in docs/tpms.md. Default chord tolerance: 20 um (the floor).
case:
  id: phantom_left_gyroid_1mm
  description: Synthetic head CT, 40 mm left body defect, sheet gyroid scaffold (1 mm period, 60 % porosity).
input:
  kind: phantom
  phantom:
    seed: 1
    defect:
      side: left
      length_mm: 40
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
  kind: gyroid
  tpms:
    form: sheet
    period_mm: 1.0
    porosity: 0.6
