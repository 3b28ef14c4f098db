"""rosbags layer: bag I/O, dataset converters, the replay / graph runner, recording."""
