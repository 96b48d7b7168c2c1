"""garverse.render"""
