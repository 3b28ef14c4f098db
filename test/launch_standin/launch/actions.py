"""Stand-in of launch.actions."""


class DeclareLaunchArgument:
    def __init__(self, name, *, default_value=None, description='', choices=None):
        self.name = name
        self.default_value = default_value
        self.description = description
        self.choices = choices


class IncludeLaunchDescription:
    def __init__(self, launch_description_source, *, launch_arguments=None):
        self.launch_description_source = launch_description_source
        self.launch_arguments = list(launch_arguments or [])
