"""The fit methods (baseline trapezoid, trapezoid NLP, free form, MPC, classical washout) and their result."""
