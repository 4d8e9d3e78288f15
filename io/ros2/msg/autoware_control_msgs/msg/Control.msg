# Control message with lateral and longitudinal components

# Time this message was created
builtin_interfaces/Time stamp

# Time this configuration state is expected to be achieved in (optional)
builtin_interfaces/Time control_time

# Lateral control command
Lateral lateral

# Longitudinal control command
Longitudinal longitudinal
