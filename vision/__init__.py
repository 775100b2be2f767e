"""Pure maths of the field: camera geometry, photo-consistency, plane-sweep stereo, view selection, image
metrics. numpy / torch only: no config objects, no stage state, and nothing imported from ``stages/``,
``pipeline/``, ``scenes/`` or ``bench/``. ``cameras.py`` alone reads and writes files (the camera formats
every floor shares: transforms.json, COLMAP models)."""
