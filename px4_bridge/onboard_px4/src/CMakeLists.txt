# PX4 external modules of metatune_torch (make ... EXTERNAL_MODULES_LOCATION=<this folder's parent>,
# written by python -m px4_bridge.onboard_build): the module that flies the generated step.
set(config_module_list_external
	metatune_onboard
	PARENT_SCOPE
)
