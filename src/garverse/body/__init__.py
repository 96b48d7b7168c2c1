"""Body model adapter (anny), skinning, pose sampling and fitting a body to photos."""
