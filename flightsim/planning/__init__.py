"""Planning: the C-CPP inspection planner, the smooth timed reference, revisit routes and surface coverage."""
