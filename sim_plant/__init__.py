"""Simulated QArm joint: a stand-in for the real joint and its driver."""
