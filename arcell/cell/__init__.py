"""The whole-cell scenario: collect, plan, fix, assemble, replan, report."""
