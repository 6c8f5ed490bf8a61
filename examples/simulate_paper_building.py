"""Simulate the paper's building: no damper, the literature TMD and the paper's pick under El Centro 1940.

Run from the repository root::

    .venv/bin/python examples/simulate_paper_building.py

It prints the top-floor peak and RMS displacement of each design and the reduction against no damper, then the
response engineers design for (peak inter-story drift, floor acceleration, the damper's stroke), and saves the
top-floor histories as ``runs/simulate_paper_building.png``.
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import tmd_bayes as tb  # noqa: E402

model = tb.load_model("models/paper_10story.toml")   # the paper's 10-story building, Table I, Table II's TMD
record = model.record()                                # El Centro 1940 NS, m/s^2, 0.02 s

bare = tb.simulate(model.building, None, record)
print(f"no TMD: top-floor peak {bare.peak():.4f} m, RMS {bare.rms():.4f} m")
fig, ax = plt.subplots(figsize=(8, 3.5))
ax.plot(bare.time, bare.top_disp, lw=0.8, color="0.5", label="no TMD")
for case in ("reference", "paper"):                    # cases of the model file: the literature TMD, the paper's pick
    r = tb.simulate(model.building, model.tmd(case), record)
    print(f"{case}: top-floor peak {r.peak():.4f} m ({1 - r.peak() / bare.peak():.1%} less), "
          f"RMS {r.rms():.4f} m ({1 - r.rms() / bare.rms():.1%} less)")
    drift = r.quantity("drift")                       # every story's drift, m
    acc = r.quantity("acceleration")                  # every floor's absolute acceleration, m/s^2
    stroke = r.quantity("stroke")                     # the damper's travel relative to its floor, m
    print(f"    peak drift {abs(drift).max() * 1e3:.1f} mm, peak floor acceleration {abs(acc).max():.2f} m/s^2, "
          f"peak stroke {abs(stroke).max():.3f} m")
    ax.plot(r.time, r.top_disp, lw=0.8, label=case)
ax.set_xlabel("time [s]")
ax.set_ylabel("top-floor displacement [m]")
ax.legend()
fig.tight_layout()
Path("runs").mkdir(exist_ok=True)
fig.savefig("runs/simulate_paper_building.png", dpi=80)
print("saved runs/simulate_paper_building.png")
