"""The cell's live web view (dissertation App. A.2's web app): state from the graph's messages, a page, a server.

ROS-free: ``arcell_nodes.dashboard`` feeds :class:`~arcell.dashboard.state.DashboardState` from the
topics and services and runs :class:`~arcell.dashboard.server.DashboardServer` in its own thread.
"""
