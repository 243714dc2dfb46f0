"""CatheterRLPlanner: the 3D Slicer scripted module.

The planning logic lives in the pure-Python ``CatheterRLPlannerLib`` package beside this file, which
never imports Slicer; this file adapts it to MRML nodes and the module panel.
"""

from slicer.ScriptedLoadableModule import ScriptedLoadableModule


class CatheterRLPlanner(ScriptedLoadableModule):
    """Module metadata shown in Slicer's module list and help panel."""

    def __init__(self, parent):
        ScriptedLoadableModule.__init__(self, parent)
        self.parent.title = "Catheter RL Planner"
        self.parent.categories = ["IGT"]
        self.parent.dependencies = []
        self.parent.contributors = ["CatheterRLPlanner developers"]
        self.parent.helpText = (
            "Plans curvilinear steerable-catheter trajectories for keyhole neurosurgery, from an entry point "
            "on the skull to a deep target, avoiding blood vessels (thresholded ToF angiography) and the "
            "corticospinal tracts, with clearance for the catheter's diameter and within its curvature limit. "
            "Planners: GA3C reinforcement learning, A* and RRT*.")
        self.parent.acknowledgementText = (
            "Reproduces and extends A. Segato, L. Sestini, A. Castellano, E. De Momi, "
            "\"GA3C Reinforcement Learning for Surgical Steerable Catheter Path Planning\", "
            "IEEE ICRA 2020, pp. 2429-2435, doi:10.1109/ICRA40945.2020.9196954. "
            "Sample anatomy: MNI ICBM152 2009a template (McConnell Brain Imaging Centre) and DIPY sample bundles.")
        # Slicer picks up Resources/Icons/CatheterRLPlanner.png by the module's name.
