#!/usr/bin/env sh
# Compile steerlab_drive for an Arduino Uno/Nano (ATmega328P) without the Arduino IDE, to
# check that it builds: needs Debian's gcc-avr, avr-libc and arduino-core-avr packages.
# Flash the resulting .hex with: avrdude -p m328p -c arduino -P /dev/ttyACM0 -b 115200 -U flash:w:OUT.hex
# (the Arduino IDE or arduino-cli can build and flash the sketch folder directly, too).
set -eu
sketch="$(cd "$(dirname "$0")" && pwd)/steerlab_drive/steerlab_drive.ino"
out="${1:-$(mktemp -d)}"
core=/usr/share/arduino/hardware/arduino/avr/cores/arduino
variant=/usr/share/arduino/hardware/arduino/avr/variants/standard
flags="-mmcu=atmega328p -DF_CPU=16000000L -DARDUINO=10807 -DARDUINO_AVR_UNO -DARDUINO_ARCH_AVR -Os -ffunction-sections -fdata-sections -I$core -I$variant"
mkdir -p "$out"
cd "$out"
for f in "$core"/*.c; do avr-gcc $flags -c "$f" -o "$(basename "$f").o"; done
for f in "$core"/*.S; do avr-gcc $flags -x assembler-with-cpp -c "$f" -o "$(basename "$f").o"; done
for f in "$core"/*.cpp; do
  # The sketch uses no String; Debian's WString.cpp does not build with its own avr-libc.
  [ "$(basename "$f")" = WString.cpp ] && continue
  avr-g++ $flags -std=gnu++11 -fno-exceptions -fno-threadsafe-statics -c "$f" -o "$(basename "$f").o"
done
avr-g++ $flags -std=gnu++11 -fno-exceptions -Wall -Wextra -Werror -x c++ -include Arduino.h -c "$sketch" -o sketch.o
avr-gcc -mmcu=atmega328p -Os -Wl,--gc-sections -o steerlab_drive.elf sketch.o $(ls *.o | grep -v '^sketch.o$') -lm
avr-objcopy -O ihex -R .eeprom steerlab_drive.elf steerlab_drive.hex
avr-size steerlab_drive.elf
echo "built $out/steerlab_drive.hex"
