"""Visual Foresight: action-conditioned video prediction (DNA, SNA) and its world model."""
