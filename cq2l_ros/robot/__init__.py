"""The robot as a first-class task: typed robot topics to observations, actions to commands.

Plain Python and numpy (no rclpy): the mapping, the expression language, the approximate-time
synchroniser, the typed bag reader/writer and the transition builder. Nodes adapt them.
"""
