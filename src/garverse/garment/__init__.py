"""garverse.garment"""
