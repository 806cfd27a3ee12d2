"""What the edge agent and the trainer share: conventions, sensors, data, simulator."""
