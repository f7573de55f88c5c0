"""Damage: scenarios, detection, identification and recovery, and parts attached after a
topology change."""
