"""The scenario: one parameter schema, parsed once, and the one place that turns a scenario into components.

- :mod:`.schema`: every parameter declared once (type, range, description, section), ``load_scenario`` and
  ``build_scenario`` (files, ``--set`` overrides, validation with one-line :class:`~vslam_control.errors.ConfigError`
  messages), the typed :class:`~.schema.Scenario`.
- :mod:`.files`: finding and reading scenario files: the package's config directories, the data-file lookup
  (``resolve_data_file``), YAML with one-line errors, overlays (a calibration's output) laid over a scenario.
- :mod:`.components`: scenario → typed components: ``build_robot``, ``build_simulator``, ``build_landmark_sensor``,
  ``build_camera_sensor``, ``build_intrinsics``, ``build_marker_detector``, ``build_observer``,
  ``build_controller``, ... Used alike by the offline loop, every node and the study, so they are made of the same
  objects.
"""

__all__ = ['components', 'files', 'schema']
