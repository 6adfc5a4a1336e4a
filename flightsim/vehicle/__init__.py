"""The vehicle and its flight control: hexacopter dynamics, attitude loop, MPC position controller."""
