"""redcal's library: mechanism models, transforms, the redundancy matrix, GTSAM estimation,
identifiability and pose-set design. Import the modules you need; this package root stays
light so that the command line starts fast."""

FORMS = ("ml", "paper")  # forward-transform forms (transforms.py)
OPTIMIZERS = ("lm", "gn")  # batch optimizers (calibrate.py)
ROBUST = ("huber", "cauchy", "tukey")  # robust losses (calibrate.py)
