"""Stand-in of launch: records the LaunchDescription (see ../README.md)."""


class LaunchDescription:
    def __init__(self, entities=None):
        self.entities = list(entities or [])
