"""tiwm.sim, the closed loop (tiwm-sim): scenarios of the synthetic world driven by a planner through
CAN and a vehicle model, and scored as nuPlan scores them."""
