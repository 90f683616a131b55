"""The PBF step as pure functions on pytrees: kernels, the state and parameters, neighbour
search, the domain's walls, implicit bodies, events, prescribed motion, the step itself
(`solver`) and the frame diagnostics. Imports only `jpbf.errors` and `jpbf.native`."""
