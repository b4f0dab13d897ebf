import os
import sys

# Offscreen rendering on CPU must be chosen before anything imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
