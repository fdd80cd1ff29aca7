"""Replay wing: recorded traverses in, labelled output out. A folder of frames
(:mod:`.folder`) or a ROS 2 bag (:mod:`.bag`, with the ``rosbags`` library; no ROS needed),
synchronised as the node does it (:mod:`.sync`); side-by-side videos (:mod:`.video`)."""
