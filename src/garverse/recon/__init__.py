"""Reconstruction stage: photo -> body, camera, garment masks (``body_stage``); later the full pipeline."""
