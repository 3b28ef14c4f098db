"""Stand-in of launch.substitutions."""


class LaunchConfiguration:
    def __init__(self, variable_name, *, default=None):
        self.variable_name = variable_name
        self.default = default


class PathJoinSubstitution:
    def __init__(self, substitutions):
        self.substitutions = list(substitutions)
