# @package env.cfd.solver
# The uniform c/50 grid (200 x 128 cells per level, 6 levels: finest level 4c x 2.56c, 0.75c
# behind mid-chord; explicit diffusion): the default before the local refinement, about 8x cheaper
# per plate control step than the default grid, its mean forces 3-8% from h -> 0 at 10-60 deg
# (docs/cfd.md, study 1). With env=cfd or env=cfd_variable:
#   python -m aerorl.train env=cfd cfd_grid=c50
cells_per_chord: 50
nx: 200
ny: 128
levels: 6
center_x: 0.75
diffusion: explicit
max_substeps: 24
