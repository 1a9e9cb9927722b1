// steerlab_drive: Arduino (ATmega328P: Uno / Nano) firmware for two stepper motors behind
// STEP/DIR drivers (A4988, DRV8825, TMC2208 in STEP/DIR mode), e.g. on a CNC shield v3.
//
// It speaks the steerlab serial line protocol (docs/real_robot.md, and
// robot_agent/backends/serial_protocol.py) at 115200 baud:
//
//   P <seq>                                      -> A <seq> steerlab 1
//   C <steps_per_m> <max_steps_s> <accel_steps_s2> <watchdog_ms> <seq>   -> A <seq>
//   V <left_mm_s> <right_mm_s> <seq>             -> A <seq> <l_steps_s> <r_steps_s> <l_pos> <r_pos>
//   H <seq>                                      -> A <seq>
//   S <seq>                                      -> A <seq> 0 0 <l_pos> <r_pos>
//   errors: E <seq> PARSE|UNKNOWN|RANGE|UNCONFIGURED|OVERFLOW
//   unsolicited: "R steerlab 1" at boot, "W TIMEOUT" when the watchdog stops the motors.
//
// Safety: the watchdog runs here, not on the computer. If, while moving, no V or H arrives for
// watchdog_ms (300 ms until configured otherwise), the target speeds drop to zero and the motors ramp
// down. Speeds are refused until the host has sent C. The drivers are disabled after one
// second at rest.
//
// Step pulses come from a 20 kHz Timer1 interrupt with one phase accumulator per motor, so
// serial traffic does not disturb the step timing. Pins use direct port access (PORTD).

#include <Arduino.h>

// --- wiring (CNC shield v3: X = left, Y = right) ------------------------------------------
const uint8_t LEFT_STEP = 2, RIGHT_STEP = 3;  // PORTD bits 2, 3
const uint8_t LEFT_DIR = 5, RIGHT_DIR = 6;    // PORTD bits 5, 6
const uint8_t ENABLE_PIN = 8;                 // active low
// One motor is mounted mirrored: flip its direction here, not in the host's maths.
const bool INVERT_LEFT = true, INVERT_RIGHT = false;

const uint32_t TICK_HZ = 20000;     // Timer1 rate: the fastest possible step rate
const uint8_t LINE_MAX = 64;
const char FW_NAME[] = "steerlab";
const uint8_t FW_PROTOCOL = 1;

// --- state shared with the interrupt -------------------------------------------------------
volatile int32_t speed_sps[2] = {0, 0};  // current signed steps/s
volatile int32_t position[2] = {0, 0};   // signed step counters
volatile uint32_t phase[2] = {0, 0};

// --- configuration and control (main loop only) --------------------------------------------
int32_t steps_per_m = 0;        // 0 = not configured
int32_t max_steps_s = 0;
int32_t accel_steps_s2 = 4000;
uint32_t watchdog_ms = 300;
int32_t target_sps[2] = {0, 0};
uint32_t last_feed_ms = 0, last_ramp_ms = 0, last_motion_ms = 0;
bool watchdog_tripped = false;

char line[LINE_MAX + 1];
uint8_t line_len = 0;
bool overflow = false;

ISR(TIMER1_COMPA_vect) {
  // Lower last tick's pulses (a 50 us pulse, far above the drivers' 1-2 us minimum).
  PORTD &= ~(_BV(2) | _BV(3));
  for (uint8_t m = 0; m < 2; m++) {
    int32_t v = speed_sps[m];
    if (v == 0) continue;
    phase[m] += (uint32_t)(v < 0 ? -v : v);
    if (phase[m] >= TICK_HZ) {
      phase[m] -= TICK_HZ;
      PORTD |= _BV(2 + m);
      position[m] += (v < 0) ? -1 : 1;
    }
  }
}

void setDirections() {
  bool lf = (speed_sps[0] >= 0) != INVERT_LEFT;
  bool rf = (speed_sps[1] >= 0) != INVERT_RIGHT;
  if (lf) PORTD |= _BV(5); else PORTD &= ~_BV(5);
  if (rf) PORTD |= _BV(6); else PORTD &= ~_BV(6);
}

void setSpeeds(int32_t l, int32_t r) {
  noInterrupts();
  speed_sps[0] = l;
  speed_sps[1] = r;
  interrupts();
  setDirections();  // direction set-up time (>200 ns) passes before the next 50 us tick
}

void readPositions(int32_t *l, int32_t *r) {
  noInterrupts();
  *l = position[0];
  *r = position[1];
  interrupts();
}

void reply(const char *kind, uint32_t seq, const char *rest) {
  Serial.print(kind);
  Serial.print(' ');
  Serial.print(seq);
  if (rest && rest[0]) {
    Serial.print(' ');
    Serial.print(rest);
  }
  Serial.print('\n');
}

void replyMotion(uint32_t seq) {
  int32_t l, r;
  readPositions(&l, &r);
  Serial.print("A ");
  Serial.print(seq);
  Serial.print(' ');
  Serial.print(target_sps[0]);
  Serial.print(' ');
  Serial.print(target_sps[1]);
  Serial.print(' ');
  Serial.print(l);
  Serial.print(' ');
  Serial.print(r);
  Serial.print('\n');
}

// Parse up to `n` space-separated integers after the command letter. Returns how many.
uint8_t parseInts(char *s, long *out, uint8_t n) {
  uint8_t k = 0;
  char *end;
  while (k < n) {
    while (*s == ' ') s++;
    if (!*s) break;
    long v = strtol(s, &end, 10);
    if (end == s || (*end != ' ' && *end != '\0')) return 255;  // not a number
    out[k++] = v;
    s = end;
  }
  while (*s == ' ') s++;
  return *s ? 255 : k;  // trailing garbage
}

void handleLine(char *s) {
  char cmd = s[0];
  long a[6];
  uint8_t n = parseInts(s + 1, a, 6);
  if (n == 255 || n == 0 || (s[1] != ' ')) {
    reply("E", 0, "PARSE");
    return;
  }
  uint32_t seq = (uint32_t)a[n - 1];
  switch (cmd) {
    case 'P':
      if (n != 1) break;
      Serial.print("A ");
      Serial.print(seq);
      Serial.print(' ');
      Serial.print(FW_NAME);
      Serial.print(' ');
      Serial.print(FW_PROTOCOL);
      Serial.print('\n');
      return;
    case 'C':
      if (n != 5) break;
      if (a[0] <= 0 || a[1] <= 0 || a[1] > (long)(TICK_HZ / 2) || a[2] <= 0 || a[3] < 50 || a[3] > 5000) {
        reply("E", seq, "RANGE");
        return;
      }
      steps_per_m = a[0];
      max_steps_s = a[1];
      accel_steps_s2 = a[2];
      watchdog_ms = (uint32_t)a[3];
      last_feed_ms = millis();
      reply("A", seq, "");
      return;
    case 'V': {
      if (n != 3) break;
      if (steps_per_m == 0) {
        reply("E", seq, "UNCONFIGURED");
        return;
      }
      // mm/s * steps/m / 1000 = steps/s; |mm/s| <= 65535 keeps the product inside int32.
      if (labs(a[0]) > 65535L || labs(a[1]) > 65535L) {
        reply("E", seq, "RANGE");
        return;
      }
      int32_t l = (int32_t)((a[0] * steps_per_m) / 1000L);
      int32_t r = (int32_t)((a[1] * steps_per_m) / 1000L);
      if (labs(l) > max_steps_s || labs(r) > max_steps_s) {
        reply("E", seq, "RANGE");
        return;
      }
      target_sps[0] = l;
      target_sps[1] = r;
      last_feed_ms = millis();
      watchdog_tripped = false;
      replyMotion(seq);
      return;
    }
    case 'H':
      if (n != 1) break;
      last_feed_ms = millis();
      reply("A", seq, "");
      return;
    case 'S':
      if (n != 1) break;
      target_sps[0] = target_sps[1] = 0;
      setSpeeds(0, 0);
      replyMotion(seq);
      return;
    default:
      reply("E", seq, "UNKNOWN");
      return;
  }
  reply("E", seq, "PARSE");  // right command, wrong number of fields
}

void readSerial() {
  while (Serial.available()) {
    char c = (char)Serial.read();
    if (c == '\r') continue;
    if (c == '\n') {
      if (overflow) {
        reply("E", 0, "OVERFLOW");
      } else if (line_len > 0) {
        line[line_len] = '\0';
        handleLine(line);
      }
      line_len = 0;
      overflow = false;
    } else if (line_len < LINE_MAX) {
      line[line_len++] = c;
    } else {
      overflow = true;
    }
  }
}

// Move current speeds toward the targets at accel_steps_s2, every 5 ms.
void ramp(uint32_t now) {
  if (now - last_ramp_ms < 5) return;
  int32_t dv = (int32_t)((accel_steps_s2 * (int32_t)(now - last_ramp_ms)) / 1000L);
  last_ramp_ms = now;
  if (dv < 1) dv = 1;
  int32_t cur[2] = {speed_sps[0], speed_sps[1]};
  for (uint8_t m = 0; m < 2; m++) {
    int32_t d = target_sps[m] - cur[m];
    if (d > dv) d = dv;
    if (d < -dv) d = -dv;
    cur[m] += d;
  }
  setSpeeds(cur[0], cur[1]);
  bool moving = cur[0] != 0 || cur[1] != 0 || target_sps[0] != 0 || target_sps[1] != 0;
  if (moving) last_motion_ms = now;
  digitalWrite(ENABLE_PIN, (now - last_motion_ms < 1000) ? LOW : HIGH);
}

void watchdog(uint32_t now) {
  if (steps_per_m == 0 || watchdog_tripped) return;
  if (target_sps[0] == 0 && target_sps[1] == 0) {
    last_feed_ms = now;  // nothing to stop: a robot at rest never trips
    return;
  }
  if (now - last_feed_ms > watchdog_ms) {
    target_sps[0] = target_sps[1] = 0;
    watchdog_tripped = true;
    Serial.print("W TIMEOUT\n");
  }
}

void setup() {
  pinMode(LEFT_STEP, OUTPUT);
  pinMode(RIGHT_STEP, OUTPUT);
  pinMode(LEFT_DIR, OUTPUT);
  pinMode(RIGHT_DIR, OUTPUT);
  pinMode(ENABLE_PIN, OUTPUT);
  digitalWrite(ENABLE_PIN, HIGH);  // drivers off until there is something to do
  Serial.begin(115200);

  noInterrupts();
  TCCR1A = 0;
  TCCR1B = _BV(WGM12) | _BV(CS11);          // CTC, prescaler 8: 2 MHz
  OCR1A = (F_CPU / 8 / TICK_HZ) - 1;        // 99 -> 20 kHz
  TIMSK1 = _BV(OCIE1A);
  interrupts();

  last_feed_ms = last_ramp_ms = millis();
  last_motion_ms = 0;
  Serial.print("R ");
  Serial.print(FW_NAME);
  Serial.print(' ');
  Serial.print(FW_PROTOCOL);
  Serial.print('\n');
}

void loop() {
  uint32_t now = millis();
  readSerial();
  watchdog(now);
  ramp(now);
}
