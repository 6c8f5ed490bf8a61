"""Make the calibration demo's "measured" data: the paper's 10-story building with every story at 0.9x its
nominal stiffness except story 3 at 0.7x (nominal damping and mass), under the first 10 s of El Centro, the
absolute accelerations of floors 3, 6, 8 and 10 (RK4 at the record's 0.02 s) plus Gaussian noise of 5 % of each
channel's RMS (seed 20261217). Run from the repository root:

    .venv/bin/python examples/calibration/make_demo.py
"""

from pathlib import Path

import numpy as np

from tmd_bayes.config import load_model
from tmd_bayes.inference.calibration import simulate_measurement, write_calibration_csv
from tmd_bayes.physics.records import named_record

HERE = Path(__file__).resolve().parent
TRUTH = [0.9, 0.9, 0.7, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9, 1.0]  # stiffness_scale[1..10], damping_scale

if __name__ == "__main__":
    model = load_model(HERE.parent.parent / "models" / "paper_10story_calibration.toml")
    data = simulate_measurement(model.extra["structure"], TRUTH, named_record("elcentro").segment(10.0),
                                (3, 6, 8, 10), 0.05, np.random.default_rng(20261217))
    write_calibration_csv(HERE / "demo_10story.csv", data)
    print(f"wrote {HERE / 'demo_10story.csv'}")
