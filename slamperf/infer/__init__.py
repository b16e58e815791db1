"""Speed: a preprocessing cache for training input, an online predictor, model export."""
