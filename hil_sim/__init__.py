"""HIL simulator: the orthosis MCU emulated over CAN against a physics plant (see docs/INTERFACES.md §2).

Modules: `plant` (Plant protocol, SensorTruth, playback plant), `sensor_models`, `mcu`, `faults`,
`pacing`, `transport`, `demo`, `plots`, `cli` (`afo-hil`). Nothing is imported eagerly here.
"""
