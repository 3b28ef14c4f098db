"""Stand-in of launch_ros.substitutions."""


class FindPackageShare:
    def __init__(self, package):
        self.package = package
