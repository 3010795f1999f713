"""vismpc: visual model-based control of robot manipulation.

Visual Foresight (video prediction + CEM) and Keypoints into the Future (dense correspondence
keypoints + MLP dynamics + MPPI) in one library, with MuJoCo pushing environments.
"""

__version__ = "0.1.0"
