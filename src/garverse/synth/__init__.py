"""garverse.synth"""
