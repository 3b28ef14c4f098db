# rosdep keys for mvg_ros's pip-only dependencies, which rosdistro's rosdep/python.yaml does not
# define. Add this file as a rosdep source, then `rosdep install` resolves every key of package.xml:
#   echo "yaml file://$PWD/src/mvg_ros/rosdep.yaml" | sudo tee /etc/ros/rosdep/sources.list.d/50-mvg-ros.list
#   rosdep update && rosdep install --from-paths src --ignore-src -y
# Versions: requirements.txt pins the ones this package is tested with.
python3-rosbags-pip:
  debian:
    pip:
      packages: [rosbags]
  ubuntu:
    pip:
      packages: [rosbags]
python3-rerun-sdk-pip:
  debian:
    pip:
      packages: [rerun-sdk]
  ubuntu:
    pip:
      packages: [rerun-sdk]
python3-foxglove-sdk-pip:
  debian:
    pip:
      packages: [foxglove-sdk]
  ubuntu:
    pip:
      packages: [foxglove-sdk]
python3-websockets-pip:
  debian:
    pip:
      packages: [websockets]
  ubuntu:
    pip:
      packages: [websockets]
