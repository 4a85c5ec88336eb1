"""The Treadmill contract, the safety layer and the device drivers."""
