"""Print the pinned set of a venv for requirements.lock: every distribution pip installed.

The ros-* wheels also carry metadata of the packages they bundle (rclpy, std_msgs, ...); those
are not installable on their own, have no INSTALLER record, and are left out.
"""
from importlib.metadata import distributions

pins = set()
for dist in distributions():
    if (dist.read_text("INSTALLER") or "").strip() != "pip":
        continue
    name = dist.metadata["Name"]
    if name.lower() not in {"pip", "opm-control", "opm_control"}:
        pins.add(f"{name}=={dist.version}")
print("# Full pinned set of a venv built from requirements.txt, used as constraints.")
print("# Regenerate: make lock")
print("\n".join(sorted(pins, key=str.lower)))
