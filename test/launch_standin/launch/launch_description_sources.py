"""Stand-in of launch.launch_description_sources."""


class PythonLaunchDescriptionSource:
    def __init__(self, launch_file_path):
        self.launch_file_path = launch_file_path
