# SPDX-License-Identifier: GPL-3.0-or-later
"""DiffGrasp add-on (bpy only here; the work is done by diffgrasp_core).

So far: the add-on preferences (where a user's real SMPL-X files live). The sidebar panel and the
Generate Grasp operator arrive with the add-on issue."""
import bpy


class DIFFGRASP_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    smplx_dir: bpy.props.StringProperty(
        name="SMPL-X folder",
        description="Folder holding smplx/SMPLX_{NEUTRAL,MALE,FEMALE}.npz from smpl-x.is.tue.mpg.de; "
                    "empty = the bundled free body",
        subtype="DIR_PATH",
        default="",
    )

    def draw(self, context):
        col = self.layout.column()
        col.prop(self, "smplx_dir")
        col.label(text="Leave empty to use the bundled free body (CC0, built from MakeHuman).")


classes = (DIFFGRASP_AP_preferences,)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
