"""Survey simulator (PV station scene, thermal rendering, flight plan, sensors) and evaluator."""
