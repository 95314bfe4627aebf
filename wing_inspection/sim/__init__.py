"""The simulator: procedural aircraft with damage, hangar scene, drone flights rendered into bags with truth."""
