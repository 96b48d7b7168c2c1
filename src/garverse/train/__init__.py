"""garverse.train"""
