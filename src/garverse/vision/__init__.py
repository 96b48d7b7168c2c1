"""Photo perception below the stages: person detection and MediaPipe pose (``person``,
``detect``) and garment masks from a photo (``masks``). Used by reconstruction (``recon``) and by
trainers (``train``); depends only on ``core``, ``geometry``, ``io`` and ``body``."""
