"""The learning core: domains, simulated and recorded users, the directional
interface, ORBIT and its baselines. No HTTP, browser or SQL code lives here."""
