"""The input and output boundary: files and messages in, validated values out.

ROS 2 messages (CDR) and their type hashes (``io.rostypes``), per-message validation, session files (any bag) to
``Samples`` (CDR streams decoded per layout group: ``io.cdrbatch``),
calib.yaml, rosbag2 writing (all of it), plain trajectory formats (TUM, CSV,
OpenCV station pairs).

May import: ``core``, ``estimator.config``, ``estimator.errors``,
``estimator.progress``. Nothing above (timing, solve, wire, sim).
"""
