"""The network's two tasks, named once: every module that loops over or checks tasks uses :data:`TASKS`."""
TASKS = ("flow", "disparity")
