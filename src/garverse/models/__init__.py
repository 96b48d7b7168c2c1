"""garverse.models"""
