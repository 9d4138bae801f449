"""redcal's library: mechanism models, transforms, the redundancy matrix, GTSAM estimation,
identifiability and pose-set design. Import the modules you need; this package root stays
light so that the command line starts fast."""

FORMS = ("ml", "paper")  # forward-transform forms (transforms.py)
OPTIMIZERS = ("lm", "gn")  # batch optimizers (calibrate.py)
ROBUST = ("huber", "cauchy", "tukey")  # robust losses (calibrate.py)
CRITERIA = ("D", "A", "E", "task")  # design criteria (design.py)
ALGORITHMS = ("exchange", "greedy")  # design algorithms (design.py)
DEFAULT_GRID = 17  # design candidates: a 17 x 17 grid (for tetra2dof it holds the paper's 5 x 5)
