# Sourced by the scripts: installs the system packages once and points Vulkan at Mesa's
# lavapipe when no other driver is wanted (GALA_VK_ANY_DRIVER=1 keeps every ICD visible).
set -euo pipefail
if ! ldconfig -p 2>/dev/null | grep -q libvulkan.so.1 || ! ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1 \
   || ! command -v spirv-val >/dev/null; then
  "$(dirname "${BASH_SOURCE[0]}")/install-deps"
fi
if [ -z "${GALA_VK_ANY_DRIVER:-}" ] && [ -z "${VK_DRIVER_FILES:-}" ] && ! ls /usr/share/vulkan/icd.d/nvidia* /etc/vulkan/icd.d/nvidia* >/dev/null 2>&1; then
  lvp=$(ls /usr/share/vulkan/icd.d/lvp_icd*.json | head -1)
  export VK_DRIVER_FILES="$lvp" VK_ICD_FILENAMES="$lvp"
fi
