"""Export of the rigged head for engines and DCC tools: glTF 2.0 binary (own writer),
OBJ/MTL, a three.js viewer page, and the checks that open them in real tools."""
