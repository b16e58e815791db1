"""Predict and export stages: the online predictor, model export and int8 quantisation."""
