"""FrankaKitchen-v1 (gymnasium-robotics): the 9-DoF Franka, seven sub-tasks, scripted experts, 4-task episodes."""
