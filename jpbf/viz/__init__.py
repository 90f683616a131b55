"""Pictures: matplotlib and VTK renderings of trajectories (`render`, `render_vtk`) and the
live viewer (`view`)."""
