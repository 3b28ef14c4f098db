"""Stand-in of launch.actions."""


class DeclareLaunchArgument:
    def __init__(self, name, *, default_value=None, description='', choices=None):
        self.name = name
        self.default_value = default_value
        self.description = description
        self.choices = choices
