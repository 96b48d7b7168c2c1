"""garverse.register"""
