"""garverse.evaluate"""
