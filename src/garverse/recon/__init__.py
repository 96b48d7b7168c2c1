"""garverse.recon"""
