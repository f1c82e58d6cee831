import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LAB_HEADLESS", "1")  # notebooks under nbval show static previews, not viewers
