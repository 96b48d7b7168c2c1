"""Thin command-line entry points; no logic lives here."""
