"""garverse.sim"""
