"""What runs on the robot computer: bundles (read and write), the inference graph, the embodiments, the adaptation
runtime and the adapted policy that acts."""
