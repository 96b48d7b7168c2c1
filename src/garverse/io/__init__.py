"""Readers and writers, atomic writes, manifests with schema versions."""
