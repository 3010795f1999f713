"""The keypoint paper's Autoencoder baseline: a convolutional autoencoder trained jointly with the
keypoint dynamics on its latent (`model.py`)."""
