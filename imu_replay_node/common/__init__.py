"""What every layer of the package uses, no ROS needed: the user-facing errors and the one-line
error contract of the command-line tools (:mod:`.errors`), parameter tables (:mod:`.parameter_table`)
and parameter files (:mod:`.config_files`).

Imports: the standard library, numpy and PyYAML only; nothing else of the project.
"""
