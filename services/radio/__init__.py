"""The radio link to the fish: the frame format (`frames`), and later the gateway and the firmware
in software. services/radio/README.md specifies the format to the byte."""
