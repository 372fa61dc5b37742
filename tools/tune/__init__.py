"""Live tuning, the operator's side: the client of the firmware's parameter requests
(:mod:`tools.tune.client`), ``twip tune save``'s writer of the robot file (:mod:`tools.tune.save`)
and the Foxglove parameters of ``twip live --tune`` (:mod:`tools.tune.foxglove`). docs/tune.md."""
