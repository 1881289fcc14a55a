"""What the policy server runs (torch; not the robot computer): bundles (read and write), the inference graph,
test-time adaptation and its report, and the hierarchy policy that acts."""
