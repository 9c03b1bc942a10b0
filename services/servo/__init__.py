"""servo: target lines and image features in, tip twist commands out (IBVS with a learned
inverse image Jacobian, height compensation, the motion mixer and the approach/scan stages).

It never reads simulation truth: it sees what a real system would see (features, height,
robot state, targets). See ``docs/servo.md``.
"""
