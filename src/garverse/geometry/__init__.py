"""Pure geometry functions (numpy / scipy / torch); no stage logic, no I/O."""
