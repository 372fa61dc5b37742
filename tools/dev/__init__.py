"""Developer scripts: the socketcan tests in a VM (vcan_tests), the robot's install in a fresh venv
(check_install), and the measurements behind docs/realtime.md (live_speed, realtime_table). Not
user commands: ``python -m tools.dev.<script>`` (the Makefile's targets run them)."""
