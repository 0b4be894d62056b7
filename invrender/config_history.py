"""Config keys of earlier releases, for the one-line error that names where each lives
now (:func:`invrender.config.load_config`)."""

#: Keys of earlier releases → where they live now (a one-line error names the new place).
MOVED_KEYS = {
    "fit.steps": "fit.stop.max_steps", "fit.lr": "fit.optim.lr",
    "fit.lr_final_factor": "fit.optim.lr_final_factor",
    "fit.roughness_lr_factor": "fit.optim.lobe_lr_factor",
    "fit.roughness_delay": "fit.optim.lobe_delay",
    "fit.supersample": "fit.render.supersample", "fit.light_samples": "fit.render.light_samples",
    "fit.ambient_samples": "fit.render.ambient_samples", "fit.mip": "fit.render.texture.mip",
    "fit.max_anisotropy": "fit.render.texture.max_anisotropy",
    "fit.loss_scale": "fit.loss.relative_scale", "fit.loss.scale": "fit.loss.relative_scale",
    "fit.height_smoothness": "fit.priors.height_smoothness",
    "fit.roughness_init": "fit.init.values.roughness", "fit.albedo_init": "fit.init.values.albedo",
    "fit.refine_cameras": "fit.geometry.refine_cameras",
    "fit.refine_vertices": "fit.geometry.refine_vertices", "fit.geometry_lr": "fit.geometry.lr",
    "fit.silhouette_weight": "fit.geometry.silhouette_weight",
    "fit.silhouette_sigma": "fit.geometry.silhouette_sigma",
    "fit.test_pose_steps": "fit.geometry.test_pose_steps", "material.k_s": "material.constants.k_s",
    "fit.vertex_smoothness": "fit.geometry.vertex_smoothness",
    "view.supersample": "view.render.supersample", "view.ambient": "view.render.ambient",
    "view.light_samples": "view.render.light_samples",
    "view.ambient_samples": "view.render.ambient_samples",
}
#: Keys that became sections: a plain value given for them names the field it went to.
MOVED_VALUES = {"fit.loss": "fit.loss.kind"}
