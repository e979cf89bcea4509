"""Files in, frozen records out: helicopter parameters, scenarios, the state log."""
